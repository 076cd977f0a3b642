//! What operators run against a cluster: the gRPC clients (`gallop health`, `policies`,
//! `stats`, `tag`) and the credentials a secure cluster starts from (`gallop certs`,
//! `gallop keygen`).
pub mod certs;
pub mod clients;
