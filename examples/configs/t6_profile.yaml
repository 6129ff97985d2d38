# Table 6: parameters, FLOPs and ms per image of the thermal model at 256 x 640 (give --checkpoint student.pt).
base: paper.yaml
profile: true
output-dir: runs/t6
