"""Test rigs and the fault campaign (used by tests/, tools/fault_campaign and benchmarks)."""
