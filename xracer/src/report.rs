//! Accuracy of X-Racer against the simulator's privileged truth (filled in below).
