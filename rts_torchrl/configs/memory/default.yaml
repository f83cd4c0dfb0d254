# The verified memory of MemoryConfig's defaults (rts_torchrl/deploy/config.py): prefixes up
# to the progress peak of episodes with P >= eta, oracle stage signal.
