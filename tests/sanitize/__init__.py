"""Sanitizer build checks and bounded fuzz targets (tests/sanitize/run.sh); not collected by pytest."""
