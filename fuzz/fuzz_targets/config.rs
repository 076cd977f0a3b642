//! `cargo fuzz run config --sanitizer none`: see `gallop::fuzz::config`.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| gallop::fuzz::config(data));
