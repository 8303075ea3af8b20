"""Transports: python-can buses and Zenoh sessions, each behind one seam."""
