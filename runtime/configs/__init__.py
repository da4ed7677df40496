"""Built-in model configs (TOML)."""
