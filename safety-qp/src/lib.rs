//! The trusted safety core (being written; see issue 2).
