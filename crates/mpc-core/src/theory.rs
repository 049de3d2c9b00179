//! Theory mode (Theorem 1, Corollary 1): the tailored loss and its gradient. Owned by the theory work.
