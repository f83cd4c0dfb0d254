# Unverified memory: every episode, whole, no success check.
defaults:
  - default
verify: false
truncate: false
