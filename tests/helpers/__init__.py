"""Builders and checks that several test modules share (imported as ``tests.helpers``)."""
