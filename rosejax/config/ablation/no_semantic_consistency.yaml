# ablation (b): no semantic multi-view consistency L_sc
mapping:
  semantic_consistency: false
