"""schedcp: DRL-based V2X user scheduling for collaborative perception (SchedCP), end to end."""

__version__ = "0.1.0"
