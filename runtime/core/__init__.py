"""core/: errors, atomic writes, JSON files, model config, the event dtype, threads, progress, host
CPU features. Rooms and what each may import: docs/architecture.md.
"""
