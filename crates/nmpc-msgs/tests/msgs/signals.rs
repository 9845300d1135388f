//! Signal behaviour of the wait helper. It needs a process of its own, as nextest gives every
//! test, because iceoryx2's termination flag is process-global: other tests waiting in
//! parallel in the same process would consume it.

use std::sync::mpsc;
use std::time::Duration;

use nmpc_msgs::*;
use nmpc_rt::now_ns;

#[test]
fn eintr_is_retried_and_sigterm_is_reported() {
    let run = RunId::unique("sig").unwrap();
    let _cleanup = RemoveOnDrop::new(run.clone());
    let (tx, rx) = mpsc::channel();
    let run2 = run.clone();
    let waiter_thread = std::thread::spawn(move || {
        let node = create_node(&run2, "t").unwrap();
        let sub =
            Subscriber::<Estimate>::create(&node, &run2.topics(), SubscriberOptions::for_loop())
                .unwrap();
        let ctx = WaitCtx::new().unwrap();
        let waiter = ctx.waiter(&[sub.listener()]).unwrap();
        // The first wait makes iceoryx2 install its signal handlers (SIGUSR1 would otherwise
        // kill the process).
        assert_eq!(
            waiter.recv_until(&sub, 1).unwrap(),
            Recv::<Estimate>::DeadlineReached
        );
        // SAFETY: pthread_self is always valid.
        tx.send(unsafe { libc::pthread_self() }).unwrap();

        // 1) Interrupted by SIGUSR1 several times: still waits until the deadline.
        let deadline = now_ns() + 150_000_000;
        let r = waiter.recv_until(&sub, deadline).unwrap();
        let woke = now_ns();
        assert_eq!(r, Recv::DeadlineReached);
        assert!(woke >= deadline, "returned {} ns early", deadline - woke);
        tx.send(libc::pthread_t::default()).unwrap();

        // 2) SIGTERM: reported as a termination request long before the 10 s deadline.
        let start = now_ns();
        let r = waiter.recv_until(&sub, now_ns() + 10_000_000_000).unwrap();
        assert_eq!(r, Recv::TerminationRequested);
        assert!(now_ns() - start < 5_000_000_000);
    });
    let tid = rx.recv().unwrap();
    for _ in 0..3 {
        std::thread::sleep(Duration::from_millis(30));
        // SAFETY: the thread is alive (it is inside its 150 ms wait) and joinable.
        assert_eq!(unsafe { libc::pthread_kill(tid, libc::SIGUSR1) }, 0);
    }
    rx.recv().unwrap();
    std::thread::sleep(Duration::from_millis(50));
    // Directed at the waiting thread: a process-directed SIGTERM may be delivered to any thread,
    // and only interrupts the epoll_wait of the thread that takes it (the others see the flag at
    // their next wait call).
    // SAFETY: iceoryx2's handler captures SIGTERM, so this does not terminate the test.
    assert_eq!(unsafe { libc::pthread_kill(tid, libc::SIGTERM) }, 0);
    waiter_thread.join().unwrap();
}
