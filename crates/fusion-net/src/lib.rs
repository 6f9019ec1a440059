//! fusion-net (under construction)
