# Table 4 (stereo, no verification): latent-level alignment only.
base: paper.yaml
mode: stereo
verification: none
no-map: true
output-dir: runs/t4_latent
