//! rgbd-io (under construction)
