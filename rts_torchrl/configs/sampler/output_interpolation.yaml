# Registry name of the sampler; see rts_torchrl.modules.samplers.SAMPLERS.
name: output_interpolation
lam: 0.5
