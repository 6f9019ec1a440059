//! dks-select (under construction)
