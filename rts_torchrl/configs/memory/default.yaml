# Verified memory: prefixes up to the progress peak of episodes with P >= eta (oracle stages).
capacity: null        # entries; null = unlimited (FIFO eviction at capacity)
interval: 1           # progress evaluation interval Delta (decision steps)
eta: 0.95
verify: true
truncate: true
estimator: stage      # stage (env stage signal) | success (env success label) | critic
critic: null          # critic checkpoint for estimator=critic
dir: null             # persist the memory here; a later deploy continues from it
