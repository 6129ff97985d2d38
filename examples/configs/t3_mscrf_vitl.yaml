# Table 3 (stereo): MSCRF with a DINOv3 ViT-L/16 encoder, no distillation (pass --weights $VITL).
base: paper.yaml
mode: stereo
no-distill: true
backbone: vit_large_patch16_dinov3
output-dir: runs/t3_vitl
