"""Tests of the ``custom_ops`` package."""
