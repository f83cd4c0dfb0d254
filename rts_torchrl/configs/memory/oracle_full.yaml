# Oracle successful full trajectory: the env's success label, no peak truncation.
defaults:
  - default
estimator: success
truncate: false
