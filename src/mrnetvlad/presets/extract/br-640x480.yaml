# The paper's test setting: single-resolution (BR) descriptors of 640x480 images.
variant: BR
resize: 640x480
