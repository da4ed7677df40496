"""Command modules of the `eventad` CLI; each is light to import (heavy imports inside run)."""
