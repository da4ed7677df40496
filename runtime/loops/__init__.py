"""loops/: the batch and realtime runtimes. Rooms and what each may import: docs/architecture.md."""
