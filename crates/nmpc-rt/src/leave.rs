//! Leaving the loop's CPU before an exit.
//!
//! A process's exit tears its memory down (`exit_mmap`: every mapping unmapped, every locked
//! page unlocked) in the dying thread, at its scheduling priority, on its CPU. A loop process
//! has tens of MB mapped and locked (its code, and the iceoryx2 data segments it reads,
//! sized by the monitor's buffers); on this machine kind the teardown of a killed controller
//! ran 5.6 ms in one slice at `SCHED_FIFO` on the loop's CPU (`perf record -a -C 1 -g` of a
//! `--faults controller-kill` run: `do_exit` -> `exit_mmap` -> `unmap_vmas` ->
//! `munlock_folio`), where a kernel without preemption holds every other stage off. So a
//! process about to end first goes back to `SCHED_OTHER` on CPUs that are not the loop's: the
//! launcher does it to a process it is about to kill ([`leave_cpus_of`]), a loop process to
//! itself when it leaves its loop or panics ([`leave_own_cpus`]).

use crate::setup::RtError;

/// Puts every thread of process `pid` under `SCHED_OTHER` (nice unchanged) and on `cpus`
/// (none of them the loop's). Returns how many threads it moved. A thread that ended
/// meanwhile is skipped; `pid` gone is an error.
pub fn leave_cpus_of(pid: i32, cpus: &[usize]) -> Result<usize, RtError> {
    let set = cpu_set(cpus).ok_or_else(|| RtError::Os {
        op: format!("leaving for CPUs {cpus:?}"),
        source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "no CPU to go to"),
    })?;
    let dir = format!("/proc/{pid}/task");
    let tasks = std::fs::read_dir(&dir).map_err(|source| RtError::Os {
        op: format!("reading {dir}"),
        source,
    })?;
    let mut moved = 0;
    for t in tasks.flatten() {
        let Some(tid) = t.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else {
            continue;
        };
        match leave_thread(tid, &set) {
            Ok(()) => moved += 1,
            Err(RtError::Os { source, .. }) if source.raw_os_error() == Some(libc::ESRCH) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(moved)
}

/// [`leave_cpus_of`] for the calling process, onto every online CPU but those the calling
/// thread is allowed on now (its pinned CPU); onto all of them when that leaves none.
pub fn leave_own_cpus() -> Result<usize, RtError> {
    let mine = allowed_cpus()?;
    // SAFETY: plain syscall.
    let online = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) }.max(1) as usize;
    let all: Vec<usize> = (0..online.min(libc::CPU_SETSIZE as usize)).collect();
    let others: Vec<usize> = all.iter().copied().filter(|c| !mine.contains(c)).collect();
    let to = if others.is_empty() { all } else { others };
    leave_cpus_of(std::process::id() as i32, &to)
}

/// The CPUs the calling thread may run on now (its affinity mask).
pub fn allowed_cpus() -> Result<Vec<usize>, RtError> {
    // SAFETY: sched_getaffinity of this thread into a zeroed set of the size given;
    // CPU_ISSET within CPU_SETSIZE.
    unsafe {
        let mut s: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut s) != 0 {
            return Err(RtError::os("sched_getaffinity"));
        }
        Ok((0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &s))
            .collect())
    }
}

fn cpu_set(cpus: &[usize]) -> Option<libc::cpu_set_t> {
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET within CPU_SETSIZE.
    unsafe {
        let mut s: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus.iter().filter(|&&c| c < libc::CPU_SETSIZE as usize) {
            libc::CPU_SET(c, &mut s);
        }
        (libc::CPU_COUNT(&s) > 0).then_some(s)
    }
}

fn leave_thread(tid: i32, set: &libc::cpu_set_t) -> Result<(), RtError> {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: a valid sched_param and cpu_set_t; `tid` is a thread id (a dead one: ESRCH).
    unsafe {
        if libc::sched_setscheduler(tid, libc::SCHED_OTHER, &param) != 0 {
            return Err(RtError::os(format!(
                "sched_setscheduler({tid}, SCHED_OTHER)"
            )));
        }
        if libc::sched_setaffinity(tid, std::mem::size_of::<libc::cpu_set_t>(), set) != 0 {
            return Err(RtError::os(format!("sched_setaffinity({tid})")));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A child process pinned to CPU 0 is moved to the CPUs given (here: all but 0 when the
    /// machine has more than one, else 0), and a process that is gone is an error.
    #[test]
    fn a_process_is_moved_off_its_cpu_and_a_gone_one_is_an_error() {
        let mut child = std::process::Command::new("sleep")
            .arg("5")
            .spawn()
            .unwrap();
        let pid = child.id() as i32;
        // SAFETY: sysconf.
        let online = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) } as usize;
        let to: Vec<usize> = if online > 1 {
            (1..online).collect()
        } else {
            vec![0]
        };
        assert_eq!(leave_cpus_of(pid, &to).unwrap(), 1);
        // SAFETY: sched_getaffinity of the child into a zeroed set.
        let got = unsafe {
            let mut s: libc::cpu_set_t = std::mem::zeroed();
            assert_eq!(
                libc::sched_getaffinity(pid, std::mem::size_of::<libc::cpu_set_t>(), &mut s),
                0
            );
            s
        };
        for c in 0..online {
            // SAFETY: CPU_ISSET within CPU_SETSIZE.
            assert_eq!(
                unsafe { libc::CPU_ISSET(c, &got) },
                to.contains(&c),
                "cpu {c}"
            );
        }
        child.kill().unwrap();
        child.wait().unwrap();
        assert!(leave_cpus_of(pid, &to).is_err(), "a reaped process");
        assert!(
            leave_cpus_of(std::process::id() as i32, &[]).is_err(),
            "no CPU"
        );
    }
}
