"""The pure core: decode, window, odometry, model, filter and fix. No I/O, no clock."""
