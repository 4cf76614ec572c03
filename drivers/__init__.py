"""DAQ backends behind one small interface (see drivers.base)."""
