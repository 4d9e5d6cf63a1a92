# Retargeting config in dex-retargeting's format for the bundled ability_like (6 independent of 10 joints, a 2-joint thumb).
# urdf_path is relative to urdf_dir (default: the bundled models); a free 6-DoF base (dummy joints) above the root.
retargeting:
  type: position
  urdf_path: ability_like.urdf

  # the independent joints (the <mimic> joints follow them)
  target_joint_names: ["thumb_q1", "thumb_q2", "index_q1", "middle_q1", "ring_q1", "little_q1"]
  # offline: link positions against keypoint positions, the hand flying on a free base
  target_link_names: ["thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip"]
  target_link_human_indices: [4, 8, 12, 16, 20]
  add_dummy_free_joint: true

  huber_delta: 0.02
  normal_delta: 0.004
  low_pass_alpha: 1
