# Classical stereo backend for murky water: stereo.yaml plus the local contrast normalisation
# of hazy flow images (docs/stereo.md, "Hazy images"); clear images are treated as in
# stereo.yaml. Keys not given here take the defaults, which are stereo.yaml's (tested).
haze_sigma: 8.0               # [px] local contrast normalisation window for hazy images (null: off)
haze_texture: [0.006, 0.012]  # median local deviation: full normalisation at or below, none at or above
