"""Tests of abp_train.import_official (a package, so that its conftest does not shadow tests/conftest.py)."""
