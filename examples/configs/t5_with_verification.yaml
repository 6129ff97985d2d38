# Table 5 (stereo): alignment with verification (the same run as Table 1 stereo).
base: t1_rgbhs_stereo.yaml
output-dir: runs/t5_with_verification
