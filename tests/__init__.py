"""Test suite of rts_torchrl (a package, so test module names cannot collide across folders)."""
