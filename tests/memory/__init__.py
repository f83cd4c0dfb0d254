"""Tests of rts_torchrl.memory: the success memory, progress calibration and similarity calibration."""
