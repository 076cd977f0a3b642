//! `cargo fuzz run snapshot --sanitizer none`: see `gallop::fuzz::snapshot`.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| gallop::fuzz::snapshot(data));
