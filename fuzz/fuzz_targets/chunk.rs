//! `cargo fuzz run chunk --sanitizer none`: see `gallop::fuzz::chunk`.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| gallop::fuzz::chunk(data));
