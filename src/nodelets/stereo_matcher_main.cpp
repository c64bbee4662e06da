// softtrack_stereo_matcher: the dense cloud nodelet's stereo matching, in a process of its own
// (see include/softtrack/matching_process.h). Started by the nodelet, never by hand:
//   softtrack_stereo_matcher --fd 3 --parent PID [--nice N]
// It serves match requests on the socket until the nodelet closes it, and dies with the process
// that started it.
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>

#include <opencv2/core.hpp>
#include <sys/prctl.h>
#include <sys/syscall.h>
#include <signal.h>
#include <unistd.h>

#include "softtrack/matching_process.h"

int main(int argc, char** argv)
{
  int fd = -1;
  long parent = -1;
  int nice = softtrack::MatchingProcess::kDefaultGroupNice;
  for (int i = 1; i + 1 < argc; i += 2)
  {
    if (std::strcmp(argv[i], "--fd") == 0)
      fd = std::atoi(argv[i + 1]);
    else if (std::strcmp(argv[i], "--parent") == 0)
      parent = std::atol(argv[i + 1]);
    else if (std::strcmp(argv[i], "--nice") == 0)
      nice = std::atoi(argv[i + 1]);
  }
  if (fd < 0 || parent <= 0)
  {
    std::fprintf(stderr, "softtrack_stereo_matcher: started by the dense cloud nodelet only "
                         "(usage: softtrack_stereo_matcher --fd N --parent PID [--nice N])\n");
    return 2;
  }
  // the manager's sockets and files are not this process's to hold open (a restarted manager's
  // ports, a bag): only stdio and the request socket stay
  if (syscall(SYS_close_range, static_cast<unsigned>(fd + 1), ~0U, 0) != 0)
    for (int other = fd + 1; other < 4096; ++other)
      close(other);
  // dies with the nodelet's matching thread, even if it is killed; and if it is gone already
  prctl(PR_SET_PDEATHSIG, SIGKILL);
  if (getppid() != static_cast<pid_t>(parent))
  {
    std::fprintf(stderr, "softtrack_stereo_matcher: process %ld, which is to start it, is not its parent "
                         "(gone already, or started by hand)\n", parent);
    return 1;
  }
  const std::string failed = softtrack::becomeBackgroundProcess(nice);
  if (!failed.empty())
    std::fprintf(stderr, "softtrack_stereo_matcher: could not lower its priority:%s\n", failed.c_str());
  cv::setNumThreads(1);  // the stripes are the parallelism (DisparityMatcher's own threads)
  return softtrack::serveMatching(fd);
}
