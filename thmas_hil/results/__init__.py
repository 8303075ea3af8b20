"""Results: the Trajectory result object and the recorders that write runs down."""
