//! `cargo fuzz run udp --sanitizer none`: see `gallop::fuzz::udp`.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| gallop::fuzz::udp(data));
