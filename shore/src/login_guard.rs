//! Login defences: logins limited per client address and per account (governor's
//! keyed GCRA limiters), and password hashing on a small bounded pool.
//!
//! - **Every login per address**: right or wrong, an address may start
//!   [`ADDRESS_LOGINS_BURST`] logins at once, then one every [`ADDRESS_LOGIN_EVERY`];
//!   past that its logins are refused (429) before any hashing. Spent when a login
//!   starts, so a burst sent at once is cut at the burst too, and an account's own
//!   credentials (a leaked password, a script gone wrong) cannot keep the hash
//!   workers busy for everyone else.
//! - **Per address**: after [`ADDRESS_FAILURES_BURST`] failed logins, an address gets
//!   one more try every [`ADDRESS_FAILURE_EVERY`]; until then its logins are refused
//!   (429) before any hashing, so a flood of guesses costs the shore nothing.
//! - **Per account**: after [`ACCOUNT_FAILURES_BURST`] failed logins of one account
//!   (from anywhere), the account backs off rather than locks: its logins are taken
//!   one at a time, each after [`ACCOUNT_BACKOFF`], and at most
//!   [`ACCOUNT_QUEUE`] may wait (more are refused, 429). Guessing slows to a few tries
//!   a second, while the account's owner, from an address of their own, still logs in
//!   within about `ACCOUNT_QUEUE * ACCOUNT_BACKOFF` plus one hash.
//! - **Hashing**: at most [`HASH_WORKERS`] argon2 verifications run at once; a login
//!   waits at most [`HASH_QUEUE_WAIT`] for one, then gets 503. Bounding the concurrent
//!   hashes (19 MiB of argon2 memory each, on the blocking pool) is what keeps the
//!   shore's memory flat under a burst of logins: unbounded, every blocking thread
//!   grew its own malloc arena and kept it.
//!
//! **Invariant:** every map here is bounded, so made-up user names and addresses
//! cannot grow the shore: accounts are tracked only when they exist, IPv6 addresses
//! by their /64, and at [`MAX_TRACKED`] addresses the expired entries are dropped (if
//! that is not enough, the address budgets start afresh).

use std::collections::HashMap;
use std::net::IpAddr;
use std::num::NonZeroU32;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use governor::clock::{Clock, DefaultClock};
use governor::{DefaultKeyedRateLimiter, Quota};
use tokio::sync::Semaphore;

pub const ADDRESS_LOGINS_BURST: u32 = 30;
pub const ADDRESS_LOGIN_EVERY: Duration = Duration::from_secs(2);
pub const ADDRESS_FAILURES_BURST: u32 = 10;
pub const ADDRESS_FAILURE_EVERY: Duration = Duration::from_secs(6);
pub const ACCOUNT_FAILURES_BURST: u32 = 10;
pub const ACCOUNT_FAILURE_EVERY: Duration = Duration::from_secs(6);
pub const ACCOUNT_BACKOFF: Duration = Duration::from_millis(250);
pub const ACCOUNT_QUEUE: usize = 4;
pub const HASH_WORKERS: usize = 2;
pub const HASH_QUEUE_WAIT: Duration = Duration::from_millis(1500);
/// Most addresses and accounts remembered at once.
pub const MAX_TRACKED: usize = 10_000;

/// Why a login was not even checked.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LoginRefused {
    #[error("too many failed logins from this address; retry in {} s", retry_after.as_secs().max(1))]
    Address { retry_after: Duration },
    #[error("too many logins from this address; retry in {} s", retry_after.as_secs().max(1))]
    AddressRate { retry_after: Duration },
    #[error("too many logins of this account at once; retry in {} s", retry_after.as_secs().max(1))]
    Account { retry_after: Duration },
    #[error("the shore is busy checking other logins; retry in a second")]
    Busy,
}

impl LoginRefused {
    /// The `reason` label of `seatrack_shore_logins_refused`.
    pub fn reason(&self) -> &'static str {
        match self {
            LoginRefused::Address { .. } => "address",
            LoginRefused::AddressRate { .. } => "address_rate",
            LoginRefused::Account { .. } => "account",
            LoginRefused::Busy => "busy",
        }
    }
}

/// The shore's login defences (one per shore).
pub struct LoginGuard {
    clock: DefaultClock,
    address_logins: Mutex<DefaultKeyedRateLimiter<IpAddr>>,
    address_failures: Mutex<DefaultKeyedRateLimiter<IpAddr>>,
    account_failures: DefaultKeyedRateLimiter<String>,
    /// Addresses refused until the instant.
    blocked: Mutex<HashMap<IpAddr, Instant>>,
    /// Accounts backing off until the instant.
    backing_off: Mutex<HashMap<String, (Instant, Arc<AccountSlots>)>>,
    hashing: Arc<Semaphore>,
}

/// An account in back-off: one login at a time, a few waiting.
struct AccountSlots {
    queue: Arc<Semaphore>,
    turn: Arc<Semaphore>,
}

impl AccountSlots {
    fn new() -> AccountSlots {
        AccountSlots {
            queue: Arc::new(Semaphore::new(ACCOUNT_QUEUE + 1)),
            turn: Arc::new(Semaphore::new(1)),
        }
    }
}

/// The key an address is limited by: itself, or its /64 for IPv6 (one host has many).
fn address_key(address: IpAddr) -> IpAddr {
    match address {
        IpAddr::V4(_) => address,
        IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
            Some(v4) => IpAddr::V4(v4),
            None => IpAddr::V6(std::net::Ipv6Addr::from(
                u128::from(v6) & !((1u128 << 64) - 1),
            )),
        },
    }
}

fn address_limiter(burst: u32, every: Duration) -> DefaultKeyedRateLimiter<IpAddr> {
    DefaultKeyedRateLimiter::keyed(quota(burst, every))
}

/// Spends one from `address`'s budget in `limiter`, keeping the limiter at most
/// [`MAX_TRACKED`] addresses (expired ones dropped first; if that is not enough,
/// every budget starts afresh); the wait until the next one when none is left.
fn spend(
    limiter: &Mutex<DefaultKeyedRateLimiter<IpAddr>>,
    address: IpAddr,
    burst: u32,
    every: Duration,
    clock: &DefaultClock,
) -> Result<(), Duration> {
    let mut limiter = lock(limiter);
    if limiter.len() >= MAX_TRACKED {
        limiter.retain_recent();
        limiter.shrink_to_fit();
        if limiter.len() >= MAX_TRACKED {
            *limiter = address_limiter(burst, every);
        }
    }
    limiter
        .check_key(&address)
        .map_err(|not_until| not_until.wait_time_from(clock.now()))
}

impl Default for LoginGuard {
    fn default() -> Self {
        LoginGuard::new()
    }
}

fn quota(burst: u32, every: Duration) -> Quota {
    let burst = NonZeroU32::new(burst).unwrap_or(NonZeroU32::MIN);
    Quota::with_period(every)
        .unwrap_or_else(|| Quota::per_second(NonZeroU32::MIN))
        .allow_burst(burst)
}

/// A login allowed to go on: hold it while the password is checked.
pub struct LoginPass {
    _hashing: tokio::sync::OwnedSemaphorePermit,
    _account: Option<(
        tokio::sync::OwnedSemaphorePermit,
        tokio::sync::OwnedSemaphorePermit,
    )>,
}

impl LoginGuard {
    pub fn new() -> LoginGuard {
        LoginGuard {
            clock: DefaultClock::default(),
            address_logins: Mutex::new(address_limiter(ADDRESS_LOGINS_BURST, ADDRESS_LOGIN_EVERY)),
            address_failures: Mutex::new(address_limiter(
                ADDRESS_FAILURES_BURST,
                ADDRESS_FAILURE_EVERY,
            )),
            account_failures: DefaultKeyedRateLimiter::keyed(quota(
                ACCOUNT_FAILURES_BURST,
                ACCOUNT_FAILURE_EVERY,
            )),
            blocked: Mutex::new(HashMap::new()),
            backing_off: Mutex::new(HashMap::new()),
            hashing: Arc::new(Semaphore::new(HASH_WORKERS)),
        }
    }

    /// Waits for the right to check a password of `username` from `address` (none in
    /// tests without a socket), or says why not.
    pub async fn admit(
        &self,
        address: Option<IpAddr>,
        username: &str,
    ) -> Result<LoginPass, LoginRefused> {
        let now = Instant::now();
        self.check_address(address)?;
        if let Some(address) = address.map(address_key) {
            spend(
                &self.address_logins,
                address,
                ADDRESS_LOGINS_BURST,
                ADDRESS_LOGIN_EVERY,
                &self.clock,
            )
            .map_err(|retry_after| LoginRefused::AddressRate { retry_after })?;
        }
        let slot = {
            let mut backing_off = lock(&self.backing_off);
            match backing_off.get(username) {
                Some((until, slot)) if *until > now => Some(slot.clone()),
                Some(_) => {
                    backing_off.remove(username);
                    None
                }
                None => None,
            }
        };
        let account =
            match slot {
                None => None,
                Some(slot) => {
                    let queued = slot.queue.clone().try_acquire_owned().map_err(|_| {
                        LoginRefused::Account {
                            retry_after: ACCOUNT_BACKOFF * ACCOUNT_QUEUE as u32,
                        }
                    })?;
                    let turn = slot
                        .turn
                        .clone()
                        .acquire_owned()
                        .await
                        .map_err(|_| LoginRefused::Busy)?;
                    tokio::time::sleep(ACCOUNT_BACKOFF).await;
                    Some((queued, turn))
                }
            };
        let hashing = tokio::time::timeout(HASH_QUEUE_WAIT, self.hashing.clone().acquire_owned())
            .await
            .map_err(|_| LoginRefused::Busy)?
            .map_err(|_| LoginRefused::Busy)?;
        // Again at the password check: guesses sent at once all pass the first check
        // before any of them has failed, and the failures meanwhile may block them.
        self.check_address(address)?;
        Ok(LoginPass {
            _hashing: hashing,
            _account: account,
        })
    }

    /// Refuses an address blocked by its failures (forgets an expired block).
    fn check_address(&self, address: Option<IpAddr>) -> Result<(), LoginRefused> {
        let Some(address) = address.map(address_key) else {
            return Ok(());
        };
        let now = Instant::now();
        let mut blocked = lock(&self.blocked);
        match blocked.get(&address) {
            Some(until) if *until > now => Err(LoginRefused::Address {
                retry_after: *until - now,
            }),
            Some(_) => {
                blocked.remove(&address);
                Ok(())
            }
            None => Ok(()),
        }
    }

    /// Records a failed login from `address`, of `account` when that account exists:
    /// both spend from their budgets; one with none left is refused (the address) or
    /// backs off (the account).
    pub fn failed(&self, address: Option<IpAddr>, account: Option<&str>) {
        let now = Instant::now();
        if let Some(address) = address.map(address_key) {
            let limited = spend(
                &self.address_failures,
                address,
                ADDRESS_FAILURES_BURST,
                ADDRESS_FAILURE_EVERY,
                &self.clock,
            );
            if let Err(wait) = limited {
                let mut blocked = lock(&self.blocked);
                if blocked.len() >= MAX_TRACKED {
                    blocked.retain(|_, until| *until > now);
                }
                if blocked.len() < MAX_TRACKED {
                    blocked.insert(address, now + wait);
                }
            }
        }
        if let Some(account) = account
            && let Err(not_until) = self.account_failures.check_key(&account.to_owned())
        {
            let wait = not_until.wait_time_from(self.clock.now());
            let mut backing_off = lock(&self.backing_off);
            let slots = backing_off
                .get(account)
                .map(|(_, slots)| slots.clone())
                .unwrap_or_else(|| Arc::new(AccountSlots::new()));
            backing_off.insert(account.to_owned(), (now + wait, slots));
        }
    }

    /// Addresses and accounts remembered now (for tests of the bound).
    pub fn tracked(&self) -> usize {
        lock(&self.blocked).len()
            + lock(&self.backing_off).len()
            + lock(&self.address_logins).len()
            + lock(&self.address_failures).len()
            + self.account_failures.len()
    }
}

/// Makes every allocation of 1 MiB or more its own mapping, returned to the OS when
/// freed. glibc otherwise raises its mmap threshold to the largest block freed (up to
/// 32 MiB), after which each 19 MiB argon2 buffer is carved from a malloc arena and
/// kept there: a burst of logins left the shore hundreds of MiB larger for good.
/// Called once at the shore's start-up (it is process-wide).
pub fn return_large_allocations() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets an allocator parameter; 1 MiB is a valid threshold.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 20);
    }
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(|p| p.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn an_address_is_refused_after_its_failures_and_others_are_not() {
        let guard = LoginGuard::new();
        let attacker: IpAddr = "192.0.2.7".parse().unwrap();
        let owner: IpAddr = "192.0.2.8".parse().unwrap();
        for index in 0..ADDRESS_FAILURES_BURST + 1 {
            let pass = guard.admit(Some(attacker), &format!("user-{index}")).await;
            assert!(pass.is_ok(), "attempt {index}");
            guard.failed(Some(attacker), None);
        }
        let refused = guard.admit(Some(attacker), "olga").await.err().unwrap();
        assert_eq!(refused.reason(), "address");
        assert!(guard.admit(Some(owner), "olga").await.is_ok());
    }

    #[tokio::test]
    async fn an_address_past_its_login_rate_is_refused_even_with_no_failures() {
        let guard = LoginGuard::new();
        let busy: IpAddr = "192.0.2.9".parse().unwrap();
        for index in 0..ADDRESS_LOGINS_BURST {
            // Each login right (no failure recorded), and done before the next starts.
            drop(
                guard
                    .admit(Some(busy), "olga")
                    .await
                    .unwrap_or_else(|refused| {
                        panic!("login {index} of the burst refused: {refused}")
                    }),
            );
        }
        let refused = guard.admit(Some(busy), "olga").await.err().unwrap();
        assert_eq!(refused.reason(), "address_rate");
        let LoginRefused::AddressRate { retry_after } = refused else {
            unreachable!()
        };
        assert!(retry_after <= ADDRESS_LOGIN_EVERY, "{retry_after:?}");
        // The same account from another address is untouched.
        assert!(
            guard
                .admit(Some("192.0.2.10".parse().unwrap()), "olga")
                .await
                .is_ok()
        );
    }

    #[tokio::test]
    async fn an_account_under_attack_backs_off_but_stays_reachable() {
        let guard = LoginGuard::new();
        for index in 0..ACCOUNT_FAILURES_BURST + 1 {
            // Each guess from another address: no address limit applies.
            let address: IpAddr = format!("198.51.100.{index}").parse().unwrap();
            drop(guard.admit(Some(address), "olga").await.unwrap());
            guard.failed(Some(address), Some("olga"));
        }
        let started = Instant::now();
        let pass = guard
            .admit(Some("203.0.113.1".parse().unwrap()), "olga")
            .await;
        assert!(pass.is_ok());
        assert!(started.elapsed() >= ACCOUNT_BACKOFF);
        // Another account is untouched.
        let started = Instant::now();
        drop(guard.admit(None, "ivan").await.unwrap());
        assert!(started.elapsed() < ACCOUNT_BACKOFF);
    }

    #[tokio::test]
    async fn at_most_hash_workers_run_and_the_rest_wait_then_are_busy() {
        let guard = LoginGuard::new();
        let mut held = Vec::new();
        for index in 0..HASH_WORKERS {
            held.push(guard.admit(None, &format!("u{index}")).await.unwrap());
        }
        tokio::time::pause();
        let refused = guard.admit(None, "late").await.err().unwrap();
        assert_eq!(refused, LoginRefused::Busy);
        drop(held);
        assert!(guard.admit(None, "late").await.is_ok());
    }

    #[test]
    fn made_up_addresses_stay_bounded() {
        let guard = LoginGuard::new();
        for index in 0..(MAX_TRACKED as u32 + 500) {
            let address = IpAddr::V4(std::net::Ipv4Addr::from(0x0a00_0000 + index));
            guard.failed(Some(address), None);
        }
        // A whole /64 of IPv6 addresses is one key.
        for index in 0..100u128 {
            let address = IpAddr::V6(std::net::Ipv6Addr::from((0x2001_0db8u128 << 96) + index));
            guard.failed(Some(address), None);
        }
        assert!(guard.tracked() <= MAX_TRACKED + 1, "{}", guard.tracked());
    }
}
