# Table 4 (stereo, no verification): map- and latent-level alignment.
base: paper.yaml
mode: stereo
verification: none
output-dir: runs/t4_both
