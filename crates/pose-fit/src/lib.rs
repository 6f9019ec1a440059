//! pose-fit (under construction)
