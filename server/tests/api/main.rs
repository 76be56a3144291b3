//! End-to-end tests of capsubot-server: an in-process server on port 0 with a fresh database
//! per test (and, for the crash test, the real binary killed with SIGKILL).

mod batch;
mod common;
mod conformance;
mod conventions;
mod crash;
mod dashboard;
mod deploy;
mod fits;
mod full_disk;
mod grpc;
mod hardening;
mod http;
mod layout;
mod observability;
mod outage;
mod processes;
mod provenance;
mod readme;
mod reads;
mod replicas;
mod stopping;
