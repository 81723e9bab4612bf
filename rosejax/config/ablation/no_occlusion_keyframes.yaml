# ablation (c): no occlusion-aware keyframe selection and no L_occ
mapping:
  occlusion_aware: false
