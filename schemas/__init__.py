"""Versioned table and channel schemas, shipped as package data (gmld_logs.schemas)."""
