"""Numbers quoted from the paper (../shared/paper/gstcn-paper.tex, section IV), never measured here.

RMSE in metres at 1..5 s on NGSIM I-80 + US-101 (the paper's GSTCN numbers are best of 5 samples).
Reports print them in their own column, labelled "paper (quoted)".
"""

ALL_VEHICLES = {  # Table "all vehicles"
    "MATF": [0.67, 1.51, 2.51, 3.71, 5.12],
    "GRIP-ALL": [0.64, 1.13, 1.80, 2.62, 3.60],
    "GSTCN": [0.44, 0.83, 1.33, 2.01, 2.98],
}
ONE_VEHICLE = {  # Table "one vehicle" (centre vehicle)
    "CV": [0.73, 1.78, 3.13, 4.78, 6.68],
    "V-LSTM": [0.66, 1.62, 2.94, 4.63, 6.63],
    "C-VGMM+VIM": [0.66, 1.56, 2.75, 4.24, 5.99],
    "CS-LSTM-M": [1.25, 1.24, 1.71, 2.43, 3.38],
    "CS-LSTM": [1.03, 1.13, 1.61, 2.31, 3.21],
    "GRIP": [0.37, 0.86, 1.45, 2.21, 3.16],
    "GSTCN-ONE": [0.42, 0.81, 1.29, 1.97, 2.95],
}
MODULES = {
    "without GCN": [0.66, 1.64, 2.73, 3.98, 5.30],
    "without TDE": [0.62, 1.53, 2.61, 3.84, 5.22],
    "without GRU": [0.82, 1.58, 2.50, 3.73, 5.29],
    "full": [0.44, 0.83, 1.33, 2.01, 2.98],
}
ADJACENCY = {
    "distance": [0.48, 0.88, 1.41, 2.10, 3.08],
    "ones": [1.10, 2.04, 3.09, 4.29, 5.70],
    "reciprocal": [0.44, 0.83, 1.33, 2.01, 2.98],
}
GRU_HIDDEN = {
    16: [0.48, 0.87, 1.36, 2.05, 3.06],
    32: [0.44, 0.83, 1.33, 2.01, 2.98],
    64: [0.43, 0.84, 1.36, 2.05, 3.03],
    100: [0.42, 0.83, 1.37, 2.05, 3.03],
    128: [0.42, 0.84, 1.36, 2.03, 2.99],
}
ROBUSTNESS = {
    "perfect": [0.44, 0.83, 1.33, 2.01, 2.98],
    "case I": [0.48, 0.90, 1.44, 2.14, 3.12],
    "case II": [0.48, 0.93, 1.55, 2.37, 3.53],
}
SIZE_SPEED = {  # parameters, ms per vehicle with 120 vehicles on a GTX 1080 Ti
    "MATF": (15_300_000, 0.370),
    "GRIP-ALL": (496_300, 0.322),
    "GSTCN": (48_900, 0.044),
}
NOT_RUNNABLE = {
    "MATF": "needs scene images of the road, which these data do not have",
    "GRIP / GRIP-ALL": "not implemented here (graph + LSTM model of Li et al.); quoted only",
    "C-VGMM+VIM": "hidden Markov models + variational GMMs; not implemented here; quoted only",
}
