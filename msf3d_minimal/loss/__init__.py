"""loss subpackage (see DESIGN.md)."""
