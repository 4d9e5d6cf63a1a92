# Retargeting config in dex-retargeting's format for the bundled allegro_like (16 joints, 4 fingers).
# urdf_path is relative to urdf_dir (default: the bundled models); a free 6-DoF base (dummy joints) above the root.
retargeting:
  type: position
  urdf_path: allegro_like.urdf

  # offline: link positions against keypoint positions, the hand flying on a free base
  target_link_names: ["thumb_tip", "index_tip", "middle_tip", "ring_tip", "thumb_distal", "index_distal", "middle_distal", "ring_distal"]
  target_link_human_indices: [4, 8, 12, 16, 3, 7, 11, 15]
  add_dummy_free_joint: true

  huber_delta: 0.02
  normal_delta: 0.004
  low_pass_alpha: 1
