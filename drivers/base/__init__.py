"""The differential-drive base on CAN: pure core (`core`) and python-can shell (`driver`)."""
