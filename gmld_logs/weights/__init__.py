"""Model weights shipped with the package (trained by the project; see docs/model.md)."""
