# The demo's evaluation of Corridor (VPR-Bench; $MRNETVLAD_DATA/corridor): untrained ImageNet
# VGG-16 with a k-means vocabulary on the database. The 160x120 images are upsampled to 320x240
# so every level of the L=10 pyramid has a conv5_3 map. Use: mrnetvlad evaluate --preset corridor
dataset: corridor
variants: [BR, BR+MLR, BR+SPC]
resize: 320x240
scales: "1-10"
