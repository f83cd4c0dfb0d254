"""Deployment runner tests."""
