"""eventad-deploy: export, quantize and run EventAD on embedded chips."""

__version__ = "0.1.0"
