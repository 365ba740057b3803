"""The front ultrasonic ranger on CAN: pure core (`core`) and python-can shell (`driver`)."""
