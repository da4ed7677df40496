"""capacity/: the budget, chip profiles, host calibration, stream rates, per-layer MACs. Rooms and
what each may import: docs/architecture.md.
"""
