"""verify/: stage-by-stage comparison with recorded reference outputs. Rooms and what each may
import: docs/architecture.md.
"""
