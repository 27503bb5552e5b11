# Nordland 64x32 (winter queries vs summer database, +-1 frame) at the resolution where every
# level of the L=10 pyramid fits (short side >= 151 px), as in `mrnetvlad table`.
dataset: nordland64
variants: [BR, BR+MLR, BR+SPC]
resize: 320x160
scales: "1-10"
