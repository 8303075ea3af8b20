"""Reference model of the module-board firmware: the follower agents of the TH-MAS."""
