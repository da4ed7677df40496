"""eval/: metrics, dataset evaluation, the serial/Ray worker pool. Rooms and what each may import:
docs/architecture.md.
"""
