# Table 5 (stereo): alignment without verification (the same run as Table 4's "both" row).
base: t4_both.yaml
output-dir: runs/t5_without_verification
