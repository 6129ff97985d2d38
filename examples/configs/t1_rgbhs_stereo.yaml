# Table 1, RGB-HS (Stereo); also Table 3's RGB-HS ViT-B/16 row and Table 5's "with verification" row.
base: paper.yaml
mode: stereo
output-dir: runs/t1_stereo
