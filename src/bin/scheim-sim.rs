//! `scheim-sim`: the simulated rig (see the scheim-sim crate). The binary lives in the scheimd
//! package so that scheimd's end-to-end tests can spawn it through `CARGO_BIN_EXE_scheim-sim`.

fn main() -> std::process::ExitCode {
    scheim_sim::cli::main()
}
