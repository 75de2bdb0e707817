"""lsfcorpus: annotated corpora of facial animation from optical marker captures.

The pipeline reads marker takes (C3D, TRC, CSV), stabilises and retargets them
onto a blendshape avatar, solves per-frame coefficients (Reverdy et al., AFIG
2016, eqs. 1-6), segments and annotates them with GMM-HMMs (eqs. 7-9), and
writes a versioned Parquet corpus with ELAN files and an evaluation report.
Internal units: millimetres and seconds.
"""

__version__ = "0.1.0"
