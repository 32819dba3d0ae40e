"""File formats: one module per format, numpy arrays in and out (no Mitsuba scenes)."""
