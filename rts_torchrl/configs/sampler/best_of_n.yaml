# Registry name of the sampler; see rts_torchrl.modules.samplers.SAMPLERS.
# Best-of-N: N chunks of the frozen policy's own sampler, the one the verifier over the
# success memory's candidates scores highest (BestOfNSampler).
name: best_of_n
num_samples: 4
verifier: density
bandwidth: 0.25
