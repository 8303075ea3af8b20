"""Applications: the gateway (the paper's leader on a bus), supervisor and recorder."""
