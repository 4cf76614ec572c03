"""DAQ backends behind one small interface (see sepa.drivers.base)."""
