"""CLI command groups; each module adds its commands to the typer app."""
