"""CAN logs: candump -L text (own parser), python-can's formats, and the one converter
between python-can's Message and rtrate's CanFrame."""
