"""Tests against a real SocketCAN interface (see conftest.py; run with `make test-vcan`)."""
