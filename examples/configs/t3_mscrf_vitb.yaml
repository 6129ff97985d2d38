# Table 3 (stereo): MSCRF with a DINOv3 ViT-B/16 encoder, no distillation (pass --weights $VITB).
base: paper.yaml
mode: stereo
no-distill: true
backbone: vit_base_patch16_dinov3
output-dir: runs/t3_vitb
