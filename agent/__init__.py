"""One drone's brain: the controllers (potential field, local NMPC) behind one small interface."""
