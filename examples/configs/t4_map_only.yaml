# Table 4 (stereo, no verification): map-level alignment only. The MSCRF row is t3_mscrf_vitb.yaml.
base: paper.yaml
mode: stereo
verification: none
no-latent: true
output-dir: runs/t4_map
