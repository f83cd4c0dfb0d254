# Registry name of the sampler; see rts_torchrl.modules.samplers.SAMPLERS.
name: flow_euler
