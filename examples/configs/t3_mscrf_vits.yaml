# Table 3 (stereo): MSCRF with a DINOv3 ViT-S/16 encoder, no distillation (pass --weights $VITS).
base: paper.yaml
mode: stereo
no-distill: true
backbone: vit_small_patch16_dinov3
output-dir: runs/t3_vits
