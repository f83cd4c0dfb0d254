"""Tests of rts_torchrl.modules: the RtS TensorDict modules, samplers and the RtS policy."""
