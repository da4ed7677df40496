"""model/: the bundle, preprocessing, object features, track states. Rooms and what each may
import: docs/architecture.md.
"""
