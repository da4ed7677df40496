"""Run reports: Markdown + HTML with PNG plots (matplotlib, the `report` extra)."""
