"""incremental/: the asynchronous graph branch: event graph, network, update kernels, from-scratch
references. Rooms and what each may import: docs/architecture.md.
"""
