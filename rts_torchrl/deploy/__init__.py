"""Deployment runners."""
