//! Real-time robot loops: the deploy agent and the sim-robot over the MotionSDK UDP protocol.
//! One test binary per theme: each file below was its own binary before (old name -> the
//! module of the same name here).
#[path = "../common/mod.rs"]
mod common;

mod deploy_agent;
mod sim_robot;
