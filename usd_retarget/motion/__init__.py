"""Motion in time: cubic B-spline bases, loops and travel, COM curves with their velocities."""
