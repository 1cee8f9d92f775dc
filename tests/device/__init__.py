"""Tests of the device client (exotune.device) against real files, SQLite and servers."""
