"""pyserial URL handlers of the bench (``serial.protocol_handler_packages``).

``readahead://DEVICE``: the device as pyserial's own POSIX port, whose small reads are served
from one read of everything the OS holds (``protocol_readahead``).
"""
