//! The `decode` fuzz target's check over its committed corpus (`fuzz/corpus/decode/`), and over
//! every vector in PROTOCOL.md, on the stable toolchain: what cargo-fuzz found interesting stays
//! tested where cargo-fuzz cannot run. `fuzz/README.md` says how to grow the corpus.

#[path = "../fuzz/checks/decode.rs"]
mod checks;
mod common;

use std::path::Path;

#[test]
fn the_committed_corpus_passes_the_fuzz_check() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/decode");
    let mut inputs = 0;
    let mut bytes = 0;
    for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let path = entry.expect("a directory entry").path();
        let data = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        bytes += data.len();
        checks::check(&data);
        inputs += 1;
    }
    eprintln!("{inputs} inputs, {bytes} bytes");
    assert!(inputs >= 50, "the corpus has only {inputs} inputs");
}

#[test]
fn every_spec_vector_passes_the_fuzz_check_alone_and_together() {
    let mut all = Vec::new();
    for v in common::spec_vectors() {
        checks::check(&v.bytes);
        all.extend(v.bytes);
    }
    checks::check(&all);
}
