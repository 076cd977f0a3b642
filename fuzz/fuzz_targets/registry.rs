//! `cargo fuzz run registry --sanitizer none`: see `gallop::fuzz::registry`.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| gallop::fuzz::registry(data));
