"""ops subpackage (see DESIGN.md)."""
