"""Closed-loop simulation of the TH-MAS (eq. 24) and its result object."""
