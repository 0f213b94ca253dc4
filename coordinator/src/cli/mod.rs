//! The `ddabs` binary's command line: [`args`] defines it, [`commands`] runs each command. Thin:
//! everything a command does is a library call.

pub mod args;
pub mod commands;
