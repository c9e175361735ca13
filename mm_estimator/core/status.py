"""The compiled steps' statuses (:mod:`mm_estimator.core.kernel` re-exports them; the dispatch returns
two of them without importing the kernel)."""

UPDATED, GATED, NOT_POSITIVE_DEFINITE, NOT_FINITE = 0, 1, 2, 3
BACKWARD = 4  # run(): a stamp earlier than the one before it (the caller decides)
SIZE_MISMATCH = (
    5  # z does not have one value per measured state of idx (nothing is read or written)
)
UNKNOWN_KIND = 6  # a model's kind (EKF) or linear form code is not registered (nothing changed)
