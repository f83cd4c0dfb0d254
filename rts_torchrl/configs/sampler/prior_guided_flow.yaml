# Registry name of the sampler; see rts_torchrl.modules.samplers.SAMPLERS.
name: prior_guided_flow
