"""Pipeline stages on a work directory: describe -> candidates -> verify -> optimize."""
