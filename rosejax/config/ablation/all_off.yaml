# all three ablation switches off
masks:
  long_term: false
mapping:
  semantic_consistency: false
  occlusion_aware: false
