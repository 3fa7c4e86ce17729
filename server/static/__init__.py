"""The pages' assets (a package only so that setuptools ships these files with it)."""
