"""thmas-hil: hardware-in-the-loop gateway for TH-MAS consensus control.

Reyes Dreke & Lazar, "Consensus of hierarchical multi-agent systems with a time-varying set of
active agents": a leader (the gateway) cycles through every set of sigma(m) active followers
(eqs. 15-22) while each active follower applies the consensus protocol (eq. 23).
"""

__version__ = "0.1.0"
