"""whonetd: wheel-odometry dead reckoning on the CAN bus, corrected by the WhONet RNN."""

__version__ = "0.1.0"
