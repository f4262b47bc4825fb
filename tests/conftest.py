"""Shared fixtures. The tests are a package (tests/__init__.py), so helpers import as
``tests.helpers.*`` from the repository root, which pytest puts on sys.path."""
