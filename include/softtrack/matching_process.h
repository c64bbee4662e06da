// Stereo matching in a process of its own, in a scheduling group of its own.
//
// Why a process: roslaunch starts every node in a session of its own (setsid), and Linux's
// autogroup (kernel.sched_autogroup_enabled=1, the default where processes are not put into cpu
// cgroups, e.g. without systemd) then schedules each session as one group with the same weight.
// A thread's nice value or SCHED_IDLE only counts inside its group: SGBM in the nodelet manager,
// however low its threads' priority, took the manager's full share of a contended core from the
// tracker node. A child process can start a session (and so a group) of its own and lower that
// group's weight, which any user may do. See docs/performance.md, eighth and ninth rounds: nice 10
// (weight 110 against each node's 1024) gave the same tracker latency as 19 (weight 15) at 25 Hz
// and a quarter more clouds under overload.
//
// The child is `softtrack_stereo_matcher` (stereo_matcher_main.cpp): it runs the same
// DisparityMatcher as in-process matching, fed over a socket pair (the two 8-bit images in, the
// 16-bit disparity out: ~1 MB a pair at 640x360, well under a millisecond to copy).
#pragma once

#include <algorithm>
#include <cstdint>
#include <string>
#include <sys/types.h>

#include <opencv2/core.hpp>

#include "softtrack/disparity_to_cloud.h"

namespace softtrack
{

/// `nice` within 0-19, the values a process may give itself (a lower one needs privilege).
inline int clampNice(int nice)
{
  return std::max(0, std::min(19, nice));
}

/// Lowers the priority of the calling process for background work: its own session (so its own
/// autogroup, when the kernel has them), that group's and the process's nice set to `nice`
/// (clampNice), and SCHED_IDLE for the calling thread (threads it creates inherit it). Each
/// step is best effort; the return value says which steps failed ("" if none).
std::string becomeBackgroundProcess(int nice);

/// Serves match requests on `fd` until the peer closes it (returns 0) or the stream breaks (1).
/// A request the server cannot use (bad sizes, wrong protocol) is answered with an error, never a
/// crash. The matcher is rebuilt when a request's settings differ from the last ones.
int serveMatching(int fd);

/// Client side: starts `executable` (the server) on first use, sends it pairs, restarts it when
/// it has died. Not thread-safe: one user thread (the nodelet's matching thread).
class MatchingProcess
{
public:
  static constexpr int kDefaultGroupNice = 10;

  /// `group_nice` (0-19; the child clamps it) is the nice of the child's scheduling group: its
  /// weight against each other group (roslaunch's nodes) when the cores are contended,
  /// 1024 / 1.25^nice (nice 10: 110).
  explicit MatchingProcess(std::string executable, int group_nice = kDefaultGroupNice,
                           double timeout_seconds = 10.0);
  ~MatchingProcess();
  MatchingProcess(const MatchingProcess&) = delete;
  MatchingProcess& operator=(const MatchingProcess&) = delete;

  /// Disparity (CV_16SC1, fixed point) of a CV_8UC1 pair with `settings`, computed by the child.
  /// Returns "" on success, else why it failed (the child is then stopped, and started again on
  /// the next call).
  std::string compute(const MatcherSettings& settings, const cv::Mat& left_gray, const cv::Mat& right_gray,
                      cv::Mat& disparity16);

  /// The running child's PID (0 if none).
  pid_t pid() const { return pid_; }
  /// How many times a child was started (the first start included).
  uint64_t starts() const { return starts_; }

private:
  std::string start();
  void stop();

  std::string executable_;
  int group_nice_;
  double timeout_seconds_;
  pid_t pid_ = 0;
  int fd_ = -1;
  uint64_t starts_ = 0;
};

/// Where the nodelet library's sibling executables live: the directory of the shared object
/// this function is in, plus "/softtrack" (devel and install spaces alike: lib/ and lib/softtrack/).
std::string defaultMatcherExecutable();

}  // namespace softtrack
