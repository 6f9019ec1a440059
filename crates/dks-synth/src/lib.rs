//! dks-synth (under construction)
