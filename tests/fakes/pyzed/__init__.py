"""A small fake of the ZED SDK's Python package, for tests only (put on sys.path by the test)."""
