# Retargeting config in dex-retargeting's format for the bundled shadow_like (20 independent of 24 joints, two wrist joints).
# urdf_path is relative to urdf_dir (default: the bundled models). scaling_factor: the robot's
# palm to middle fingertip, stretched, over a human hand's wrist to middle fingertip (0.18 m).
retargeting:
  type: DexPilot
  urdf_path: shadow_like.urdf
  # the independent joints (the <mimic> joints follow them)
  target_joint_names: ["WRJ2", "WRJ1", "THJ5", "THJ4", "THJ3", "THJ2", "THJ1", "FFJ4", "FFJ3", "FFJ2", "MFJ4", "MFJ3", "MFJ2", "RFJ4", "RFJ3", "RFJ2", "LFJ5", "LFJ4", "LFJ3", "LFJ2"]

  # thumb first; the vectors are every fingertip pair and the wrist to every fingertip
  wrist_link_name: "palm"
  finger_tip_link_names: ["thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip"]
  scaling_factor: 1.09

  # a thumb-finger pair closer than project_dist is closed until it opens past escape_dist
  project_dist: 0.03
  escape_dist: 0.05
  normal_delta: 0.004
  low_pass_alpha: 0.2
