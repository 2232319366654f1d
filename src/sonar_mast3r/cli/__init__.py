"""The ``sonar-mast3r`` command line."""
