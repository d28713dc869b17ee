"""migrations room."""
