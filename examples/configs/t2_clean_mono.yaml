# The table on the "clean" MS^2 of MonoTher-Depth (RGB-HS Mono against RGB-MDE): Table 1 mono with the clean
# release's training depth folder. Its folder name is not fixed here (the release names it): give it with
# --depth-folder, or edit the line below; as written the run stops at start with "no such folder".
# --depth-folder sets the folder of every split: if the clean release has only training depth, evaluate the
# student.pt again with --eval-only --depth-folder depth_filtered.
base: t1_rgbhs_mono.yaml
depth-folder: SET_THE_CLEAN_DEPTH_FOLDER
output-dir: runs/t2_clean_mono
