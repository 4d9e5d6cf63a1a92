# Retargeting config in dex-retargeting's format for the bundled svh_like (9 independent of 20 joints).
# urdf_path is relative to urdf_dir (default: the bundled models); a free 6-DoF base (dummy joints) above the root.
retargeting:
  type: position
  urdf_path: svh_like.urdf

  # the independent joints (the <mimic> joints follow them)
  target_joint_names: ["thumb_opposition", "thumb_flexion", "index_mcp", "index_pip", "middle_mcp", "middle_pip", "ring_mcp", "finger_spread", "little_mcp"]
  # offline: link positions against keypoint positions, the hand flying on a free base
  target_link_names: ["thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip", "thumb_distal", "index_distal", "middle_distal", "ring_distal", "little_distal"]
  target_link_human_indices: [4, 8, 12, 16, 20, 3, 7, 11, 15, 19]
  add_dummy_free_joint: true

  huber_delta: 0.02
  normal_delta: 0.004
  low_pass_alpha: 1
