//! Arbitrary bytes into both ends of the link; the check is in `checks/decode.rs`, which
//! `tests/fuzz_corpus.rs` also runs over the committed corpus.
#![no_main]

#[path = "../checks/decode.rs"]
mod checks;

libfuzzer_sys::fuzz_target!(|data: &[u8]| checks::check(data));
