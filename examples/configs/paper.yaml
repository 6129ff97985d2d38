# The paper's setting (RGB-HS, Sec. 4): DINOv3 ViT-B/16 student and teacher at 256 x 640, every block aligned,
# lambda_map 0.5, lambda_cos 1.0, lambda_kl 0.1, T = 1, verification by the RGB confidence, MSCRF's training schedule
# (30 epochs mono / 40 stereo, batch 6 / 4, AdamW 1e-4, cosine restarts every 10 epochs), metric depth.
# The files of the table rows inherit this one (base:); the command line still overrides every key:
#   python examples/train_ms2.py --config examples/configs/t1_rgbhs_mono.yaml --data-root $MS2 \
#       --weights $VITB --teacher-weights $VITB
backbone: vit_base_patch16_dinov3
teacher-backbone: vit_base_patch16_dinov3
img-size: [256, 640]
depth-folder: depth_filtered
lambda-map: 0.5
lambda-cos: 1.0
lambda-kl: 0.1
temperature: 1.0
verification: weight
lr: 1.0e-4
weight-decay: 0.01
max-steps: 5000
