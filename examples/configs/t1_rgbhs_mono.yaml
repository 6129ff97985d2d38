# Table 1, RGB-HS (Mono): ViT-B/16 student and teacher, alignment + verification.
base: paper.yaml
mode: mono
output-dir: runs/t1_mono
