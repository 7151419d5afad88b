# @package _global_
# The paper's SVST-SI baseline: one random reference, one view, one triangle (mj.SVST).
algorithm:
  id: svst
  name: SVST-SI
  options: {}
lambda: 1
