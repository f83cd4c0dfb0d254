"""Unit tests of rts_torchrl.functional: values checked against the paper's equations."""
