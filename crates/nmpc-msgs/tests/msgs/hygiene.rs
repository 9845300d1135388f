//! The loop's IPC calls allocate nothing, iceoryx2's code included: a publish, a receive and
//! a wait on the event after a warm-up (the connections made, the first loans' blocks in the
//! pool of `nmpc_msgs::service`), counted by the binary's `CountingAlloc` (`main.rs`). The count is
//! the process's: run under nextest (a process per test) or alone under `cargo test`
//! (`cargo test -p nmpc-msgs --test msgs hygiene::`).

use nmpc_msgs::*;
use nmpc_rt::{now_ns, Hygiene};

/// One round of the loop's pattern: publish, wait for the sample on the event, take it.
fn round(
    publisher: &Publisher<Measurement>,
    sub: &Subscriber<Measurement>,
    waiter: &Waiter<'_>,
    k: u64,
) {
    let m = Measurement {
        header: Header::new(k, k * 100_000),
        ..Measurement::default()
    };
    publisher.publish(&m).unwrap();
    let got = waiter.recv_until(sub, now_ns() + 1_000_000_000).unwrap();
    assert_eq!(got.sample().map(|m| m.header.seq), Some(k));
}

#[test]
fn publish_wait_and_receive_allocate_nothing_after_a_warm_up() {
    let run = RunId::unique("hygiene").unwrap();
    let _cleanup = RemoveOnDrop::new(run.clone());
    let node = create_node(&run, "t").unwrap();
    let topics = run.topics();
    let sub =
        Subscriber::<Measurement>::create(&node, &topics, SubscriberOptions::for_loop()).unwrap();
    let monitor =
        Subscriber::<Measurement>::create(&node, &topics, SubscriberOptions::for_monitor())
            .unwrap();
    let publisher = Publisher::<Measurement>::create(&node, &topics).unwrap();
    let ctx = WaitCtx::new().unwrap();
    let waiter = ctx.waiter(&[sub.listener()]).unwrap();
    // The warm-up: the connections, the first loans (whatever iceoryx2 sets up once). A
    // second subscriber drained now and then, as the monitor is: its first drain connects it
    // (iceoryx2 formats the connection's name), so it drains in the warm-up too.
    for k in 0..10 {
        round(&publisher, &sub, &waiter, k);
    }
    monitor.drain(|_| {}).unwrap();
    let n = 1000u64;
    let before = Hygiene::now();
    // The first allocation, if any, leaves its backtrace for the failure message.
    nmpc_rt::arm_trap_all();
    for k in 10..10 + n {
        round(&publisher, &sub, &waiter, k);
        if k % 100 == 0 {
            monitor.drain(|_| {}).unwrap();
        }
    }
    let after = Hygiene::at_loop_end().since(&before);
    eprintln!("{n} rounds: {after}");
    assert_eq!(
        after.allocations,
        0,
        "{after}; the first:\n{}",
        nmpc_rt::trapped().unwrap_or_default()
    );
}
