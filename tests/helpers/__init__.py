"""Code shared by the tests: optional dependencies (``deps``), repository paths (``paths``) and
independent references used by more than one module (``battery``)."""
