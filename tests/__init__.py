"""The test suite; a package so that test modules share ``tests.helpers`` by import."""
