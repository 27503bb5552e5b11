# Multi-resolution (BR+MLR) descriptors over the L=10 pyramid of 320x240 images (every level
# keeps a conv5_3 map at this size).
variant: BR+MLR
resize: 320x240
scales: "1-10"
