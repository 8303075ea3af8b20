"""Pure algorithm layer (no I/O): the paper's switching algorithm, topologies, consensus
protocol and leader dynamics."""
