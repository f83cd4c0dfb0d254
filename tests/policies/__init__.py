"""Tests of rts_torchrl.policies: the frozen-policy interface and the TorchRL adapters."""
