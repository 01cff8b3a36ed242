# @package _global_
# Jobs of a sweep one after the other in this process (Hydra's default).
defaults:
  - override /hydra/launcher: basic
