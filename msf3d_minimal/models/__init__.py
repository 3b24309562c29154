"""models subpackage (see DESIGN.md)."""
