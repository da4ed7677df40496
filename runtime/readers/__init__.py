"""Event, frame and annotation readers. Each yields/returns the project's own types:
events as ``EVENT_DTYPE`` arrays (eventad.runtime.events), errors as ``InputError``."""
