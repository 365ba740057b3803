"""CAN bus definitions shared by the drivers and the simulated devices: the DBC and its codec."""
