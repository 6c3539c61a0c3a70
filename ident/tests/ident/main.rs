//! Identification (`qube_ident`) on synthetic experiments from "true" plants: the by-hand
//! methods, SEM and the open-loop frequency validation. One test binary for all of them
//! (linking is what a test binary costs).

mod byhand;
mod freq;
mod sem;
