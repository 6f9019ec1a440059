//! hough-vote (under construction)
