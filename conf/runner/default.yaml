# R runs x E episodes, all runs stepped together as one batch.
defaults:
  - /schema/runner/default@_here_
  - _self_
