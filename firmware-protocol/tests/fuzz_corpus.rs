//! The `decode` fuzz target's check over its committed corpus (`fuzz/corpus/decode/`), and over
//! every vector in PROTOCOL.md, on the stable toolchain: what cargo-fuzz found interesting stays
//! tested where cargo-fuzz cannot run. `fuzz/README.md` says how to grow the corpus.

#[path = "../fuzz/checks/decode.rs"]
mod checks;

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
    let spec = include_str!("../PROTOCOL.md");
    let block = spec
        .split("```vectors")
        .nth(1)
        .and_then(|rest| rest.split("```").next())
        .expect("a vectors block");
    let mut all = Vec::new();
    for line in block.lines().filter(|l| !l.trim().is_empty()) {
        let hex = line.split('|').next().unwrap_or_default();
        let frame: Vec<u8> = hex
            .split_whitespace()
            .skip(1)
            .map(|w| u8::from_str_radix(w, 16).expect("hex"))
            .collect();
        checks::check(&frame);
        all.extend(frame);
    }
    checks::check(&all);
}
