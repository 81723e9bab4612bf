# ablation (a): no long-term keyframe in the motion mask (M_global off)
masks:
  long_term: false
