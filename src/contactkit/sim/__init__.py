"""Simulated data sources that stand in for a lab; they write raw episodes in
the contract of docs/raw-format.md."""
