"""io/: event readers and writers, clip folders, frames, annotations, dataset layouts, run inputs.
Rooms and what each may import: docs/architecture.md.
"""
