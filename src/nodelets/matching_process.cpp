// Stereo matching in a child process: the protocol, the server loop and the client (see
// include/softtrack/matching_process.h for why).
#include "softtrack/matching_process.h"

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <fstream>
#include <memory>
#include <sstream>
#include <type_traits>
#include <vector>

#include <dlfcn.h>
#include <fcntl.h>
#include <sched.h>
#include <signal.h>
#include <spawn.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <sys/wait.h>
#include <unistd.h>

extern char** environ;

namespace softtrack
{
namespace
{
constexpr uint32_t kRequestMagic = 0x314d5453;   // "STM1"
constexpr uint32_t kResponseMagic = 0x324d5453;  // "STM2"
constexpr int64_t kMaxPixels = 16LL * 1024 * 1024;
constexpr int kServerFd = 3;  ///< the socket's number in the child

static_assert(std::is_trivially_copyable<MatcherSettings>::value, "settings are sent as bytes");

struct RequestHeader
{
  uint32_t magic;
  int32_t rows;
  int32_t cols;
  MatcherSettings settings;
};

struct ResponseHeader
{
  uint32_t magic;
  int32_t ok;              ///< 1: the disparity follows; 0: message_bytes of error text follow
  uint32_t message_bytes;
};

/// Reads exactly n bytes: 1 done, 0 the peer closed before the first byte, -1 error or short read.
int readAll(int fd, void* data, std::size_t n)
{
  auto* p = static_cast<char*>(data);
  std::size_t got = 0;
  while (got < n)
  {
    const ssize_t r = ::recv(fd, p + got, n - got, 0);
    if (r > 0)
      got += static_cast<std::size_t>(r);
    else if (r == 0)
      return got == 0 ? 0 : -1;
    else if (errno != EINTR)
      return -1;
  }
  return 1;
}

bool writeAll(int fd, const void* data, std::size_t n)
{
  const auto* p = static_cast<const char*>(data);
  std::size_t sent = 0;
  while (sent < n)
  {
    // MSG_NOSIGNAL: a dead peer is an error return, not a SIGPIPE that ends the whole manager
    const ssize_t r = ::send(fd, p + sent, n - sent, MSG_NOSIGNAL);
    if (r > 0)
      sent += static_cast<std::size_t>(r);
    else if (r < 0 && errno != EINTR)
      return false;
  }
  return true;
}

bool writeMat(int fd, const cv::Mat& m)
{
  if (m.isContinuous())
    return writeAll(fd, m.data, m.total() * m.elemSize());
  for (int y = 0; y < m.rows; ++y)
    if (!writeAll(fd, m.ptr(y), m.cols * m.elemSize()))
      return false;
  return true;
}

bool sendError(int fd, const std::string& message)
{
  const ResponseHeader h{ kResponseMagic, 0, static_cast<uint32_t>(message.size()) };
  return writeAll(fd, &h, sizeof h) && writeAll(fd, message.data(), message.size());
}

std::string errnoText(const char* what)
{
  return std::string(what) + ": " + std::strerror(errno);
}
}  // namespace

std::string becomeBackgroundProcess(int nice)
{
  nice = clampNice(nice);
  std::string failed;
  if (setsid() < 0)
    failed += " setsid (" + std::string(std::strerror(errno)) + ")";
  {
    // Raising a group's nice needs no privilege; the file is absent where the kernel has no
    // autogroup, and then the group does not exist either
    std::ofstream autogroup("/proc/self/autogroup");
    if (autogroup)
    {
      autogroup << nice;
      autogroup.flush();
      if (!autogroup)
        failed += " autogroup nice";
    }
  }
  if (setpriority(PRIO_PROCESS, 0, nice) != 0)
    failed += " nice";
  sched_param idle{};
  idle.sched_priority = 0;
  if (sched_setscheduler(0, SCHED_IDLE, &idle) != 0)
    failed += " SCHED_IDLE";
  return failed;
}

int serveMatching(int fd)
{
  std::unique_ptr<DisparityMatcher> matcher;
  MatcherSettings current{};
  std::vector<uint8_t> left, right;
  while (true)
  {
    RequestHeader h{};
    const int r = readAll(fd, &h, sizeof h);
    if (r == 0)
      return 0;  // the nodelet closed its end: done
    if (r < 0)
      return 1;
    const int64_t pixels = static_cast<int64_t>(h.rows) * h.cols;
    if (h.magic != kRequestMagic || h.rows <= 0 || h.cols <= 0 || pixels > kMaxPixels)
    {
      // the payload's size is unknown: the stream cannot be followed any further
      sendError(fd, h.magic != kRequestMagic ? "not a softtrack match request (another protocol version?)" :
                                              "image size out of range");
      return 1;
    }
    left.resize(static_cast<std::size_t>(pixels));
    right.resize(static_cast<std::size_t>(pixels));
    if (readAll(fd, left.data(), left.size()) != 1 || readAll(fd, right.data(), right.size()) != 1)
      return 1;
    try
    {
      if (!matcher || std::memcmp(&current, &h.settings, sizeof current) != 0)
      {
        matcher.reset(new DisparityMatcher(h.settings));
        current = h.settings;
      }
      const cv::Mat left_gray(h.rows, h.cols, CV_8UC1, left.data()), right_gray(h.rows, h.cols, CV_8UC1, right.data());
      cv::Mat disparity16;
      matcher->compute(left_gray, right_gray, disparity16);
      const ResponseHeader ok{ kResponseMagic, 1, 0 };
      if (!writeAll(fd, &ok, sizeof ok) || !writeMat(fd, disparity16))
        return 1;
    }
    catch (const std::exception& error)
    {
      if (!sendError(fd, error.what()))
        return 1;
    }
  }
}

MatchingProcess::MatchingProcess(std::string executable, int group_nice, double timeout_seconds)
  : executable_(std::move(executable)), group_nice_(group_nice), timeout_seconds_(timeout_seconds)
{
}

MatchingProcess::~MatchingProcess()
{
  stop();
}

std::string MatchingProcess::start()
{
  stop();
  int fds[2];
  if (socketpair(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0, fds) != 0)
    return errnoText("socketpair");
  // the child's end goes to fd 3; from a number above it, so that dup2 also clears close-on-exec
  const int child_end = fcntl(fds[1], F_DUPFD_CLOEXEC, 10);
  ::close(fds[1]);
  if (child_end < 0)
  {
    ::close(fds[0]);
    return errnoText("fcntl");
  }
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_adddup2(&actions, child_end, kServerFd);
  const std::string server_fd = std::to_string(kServerFd);
  const std::string parent = std::to_string(getpid());
  const std::string nice = std::to_string(group_nice_);
  std::vector<char*> argv = { const_cast<char*>(executable_.c_str()), const_cast<char*>("--fd"),
                              const_cast<char*>(server_fd.c_str()), const_cast<char*>("--parent"),
                              const_cast<char*>(parent.c_str()), const_cast<char*>("--nice"),
                              const_cast<char*>(nice.c_str()), nullptr };
  pid_t pid = 0;
  const int spawn_error = posix_spawn(&pid, executable_.c_str(), &actions, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(&actions);
  ::close(child_end);
  if (spawn_error != 0)
  {
    ::close(fds[0]);
    return "could not start " + executable_ + ": " + std::strerror(spawn_error);
  }
  // a child that hangs must not hang the matching thread: every send and receive has a deadline
  timeval tv{};
  tv.tv_sec = static_cast<time_t>(timeout_seconds_);
  tv.tv_usec = static_cast<suseconds_t>((timeout_seconds_ - static_cast<double>(tv.tv_sec)) * 1e6);
  setsockopt(fds[0], SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
  setsockopt(fds[0], SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof tv);
  fd_ = fds[0];
  pid_ = pid;
  ++starts_;
  return "";
}

void MatchingProcess::stop()
{
  if (fd_ >= 0)
    ::close(fd_);
  fd_ = -1;
  if (pid_ > 0)
  {
    ::kill(pid_, SIGKILL);
    int status = 0;
    while (::waitpid(pid_, &status, 0) < 0 && errno == EINTR)
    {
    }
  }
  pid_ = 0;
}

std::string MatchingProcess::compute(const MatcherSettings& settings, const cv::Mat& left_gray,
                                     const cv::Mat& right_gray, cv::Mat& disparity16)
{
  if (left_gray.type() != CV_8UC1 || right_gray.type() != CV_8UC1 || left_gray.size() != right_gray.size() ||
      left_gray.empty())
    return "matching needs two 8-bit single-channel images of one size";
  if (pid_ == 0)
  {
    const std::string error = start();
    if (!error.empty())
      return error;
  }
  const RequestHeader request{ kRequestMagic, left_gray.rows, left_gray.cols, settings };
  if (!writeAll(fd_, &request, sizeof request) || !writeMat(fd_, left_gray) || !writeMat(fd_, right_gray))
  {
    const std::string error = errnoText("matching process: sending the pair failed");
    stop();
    return error + " (restarted on the next pair)";
  }
  ResponseHeader response{};
  errno = 0;  // a closed socket (the child died) leaves errno alone: not to be taken for a timeout
  if (readAll(fd_, &response, sizeof response) != 1 || response.magic != kResponseMagic)
  {
    const bool timed_out = errno == EAGAIN || errno == EWOULDBLOCK;
    std::ostringstream error;
    error << "matching process (pid " << pid_ << ") "
          << (timed_out ? "did not answer within " + std::to_string(timeout_seconds_) + " s" : "died or broke the protocol")
          << " (restarted on the next pair)";
    stop();
    return error.str();
  }
  if (response.ok != 1)
  {
    std::string message(std::min<uint32_t>(response.message_bytes, 4096), '\0');
    if (readAll(fd_, &message[0], message.size()) != 1 || response.message_bytes > message.size())
      stop();  // the stream cannot be followed any further
    return "matching process: " + message;
  }
  disparity16.create(left_gray.size(), CV_16SC1);
  if (readAll(fd_, disparity16.data, disparity16.total() * disparity16.elemSize()) != 1)
  {
    stop();
    return "matching process: the disparity was cut short (restarted on the next pair)";
  }
  return "";
}

std::string defaultMatcherExecutable()
{
  Dl_info info{};
  if (dladdr(reinterpret_cast<void*>(&defaultMatcherExecutable), &info) == 0 || info.dli_fname == nullptr)
    return "softtrack_stereo_matcher";
  std::string library = info.dli_fname;
  const auto slash = library.rfind('/');
  const std::string dir = slash == std::string::npos ? "." : library.substr(0, slash);
  return dir + "/softtrack/softtrack_stereo_matcher";
}

}  // namespace softtrack
