//! dkspose facade (under construction)
